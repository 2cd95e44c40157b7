"""The critic's training (docs/algorithms.md, "Critic, advantages and ValueNorm"): the value
loss, Huber of the plain and the clipped prediction, the larger of the two, with the ValueNorm
update made inside the loss as the reference does; the critic's step (``CriticStep``, one Adam
step on one minibatch) and ``train_critics``, its epochs of shuffled minibatches for every
critic.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax

from lvmarl.algorithms import value_norm
from lvmarl.algorithms.batching import map_leading
from lvmarl.algorithms.minibatches import run_epochs, set_orders
from lvmarl.algorithms.ppo import apply_updates


class CriticBatch(NamedTuple):
    """inputs: [B, D]; old_values: [B] (normalized units); returns: [B] (raw units). With a
    recurrent critic inputs is ``Chunks`` of B chunks and old_values, returns are [B, L]."""

    inputs: Any
    old_values: jax.Array
    returns: jax.Array


def huber(error: jax.Array, delta: float) -> jax.Array:
    """Elementwise Huber loss: ½e² inside |e| ≤ δ, δ(|e| − ½δ) outside."""
    abs_error = jnp.abs(error)
    return jnp.where(abs_error <= delta, 0.5 * error**2, delta * (abs_error - 0.5 * delta))


def value_loss(
    values: jax.Array,
    old_values: jax.Array,
    targets: jax.Array,
    value_clip: float,
    huber_delta: float,
    use_clipped: bool = True,
) -> jax.Array:
    """Mean over samples of max(huber(target − V), huber(target − V_clipped)).

    values, old_values, targets: [B], all in the same (normalized) units.
    ``V_clipped = V_old + clip(V − V_old, −value_clip, value_clip)``.
    """
    loss_plain = huber(targets - values, huber_delta)
    if not use_clipped:
        return loss_plain.mean()
    clipped = old_values + jnp.clip(values - old_values, -value_clip, value_clip)
    loss_clipped = huber(targets - clipped, huber_delta)
    return jnp.maximum(loss_plain, loss_clipped).mean()


def normalized_targets(
    norm_state: value_norm.ValueNormState, returns: jax.Array, use_value_norm: bool
) -> tuple[jax.Array, value_norm.ValueNormState]:
    """Update the normalizer with the raw returns, then normalize them with the new state."""
    if not use_value_norm:
        return returns, norm_state
    norm_state = value_norm.update(norm_state, returns)
    return value_norm.normalize(norm_state, returns), norm_state


# (params, inputs) -> values: inputs [B, D] -> [B]; a recurrent critic's ``Chunks`` -> [B, L]
ValueApply = Callable[[Any, Any], jax.Array]


class CriticStep(NamedTuple):
    """One optimizer step of a critic on one minibatch, after the init/update contract of the
    actors' ``ActorStep`` (and of an optax ``GradientTransformation``).

    init(params) -> opt_state, for one critic's parameter set.
    update(params, opt_state, norm, minibatch, learning_rate []) -> (params, opt_state, norm,
        loss []): one Adam step on the value loss; ``norm`` (a ``ValueNormState``) is updated
        with the minibatch's returns inside the loss, before the targets are normalized.
    epochs, num_minibatches: the passes over a critic's samples ``train_critics`` makes, and
        the shuffled minibatches it cuts each pass into.
    """

    init: Callable[[Any], Any]
    update: Callable[
        [Any, Any, value_norm.ValueNormState, CriticBatch, jax.Array],
        tuple[Any, Any, value_norm.ValueNormState, jax.Array],
    ]
    epochs: int = 1
    num_minibatches: int = 1


def make_critic_step(
    value: ValueApply,
    optimizer: optax.GradientTransformation,
    *,
    value_clip: float,
    huber_delta: float,
    use_clipped: bool,
    value_loss_coef: float,
    use_value_norm: bool,
    epochs: int,
    num_minibatches: int,
) -> CriticStep:
    """Build the critic's step (a ``CriticStep``): one step of ``optimizer`` (the learning rate
    applied by the step, as ``ppo.make_optimizer`` expects) on ``value_loss_coef`` ×
    ``value_loss`` of one minibatch, in normalized units with ValueNorm."""

    def loss_fn(params, norm, minibatch: CriticBatch):
        values = value(params, minibatch.inputs)
        targets, norm = normalized_targets(norm, minibatch.returns, use_value_norm)
        loss = value_loss(
            values, minibatch.old_values, targets, value_clip, huber_delta, use_clipped
        )
        return value_loss_coef * loss, norm

    def update(params, opt_state, norm, minibatch: CriticBatch, learning_rate):
        (loss, norm), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, norm, minibatch)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return apply_updates(params, updates, learning_rate), opt_state, norm, loss

    return CriticStep(optimizer.init, update, epochs, num_minibatches)


def critic_orders(
    step: CriticStep, key: jax.Array, critics: int, batch_size: int
) -> jax.Array | None:
    """The sample orders [C, epochs, B] that ``train_critics`` draws from ``key`` for C critics
    of B samples each (``minibatches.set_orders``); None with one minibatch."""
    return set_orders(key, critics, step.epochs, batch_size, step.num_minibatches)


def train_critics(
    step: CriticStep,
    params: Any,
    opt_state: Any,
    norm: value_norm.ValueNormState,
    batch: CriticBatch,
    key: jax.Array,
    learning_rate: jax.Array,
    critic_batch: int = 0,
    orders: jax.Array | None = None,
) -> tuple[Any, Any, value_norm.ValueNormState, jax.Array]:
    """Train each of C critics for ``step.epochs`` × ``step.num_minibatches`` steps on its own
    samples, the critics mapped over (``critic_batch`` side by side, as in
    ``batching.map_leading``).

    params, opt_state, norm: leading [C]; batch: inputs [C, B, D] (a recurrent critic's:
    ``Chunks`` of B chunks of L steps), old_values [C, B] (normalized units) and returns [C, B]
    (raw units; [C, B, L] with chunks).
    orders: each critic's epochs' orders [C, epochs, B] (``critic_orders``), drawn from ``key``
    if not given.
    Returns the new params, opt_state and norm, and the loss [] averaged over every step of
    every critic.
    """

    def train_one(params, opt_state, norm, data, orders):
        def one_minibatch(carry, minibatch):
            params, opt_state, norm, loss = step.update(*carry, minibatch, learning_rate)
            return (params, opt_state, norm), loss

        (params, opt_state, norm), losses = run_epochs(
            one_minibatch,
            (params, opt_state, norm),
            data,
            None,
            step.epochs,
            step.num_minibatches,
            orders,
        )
        return params, opt_state, norm, losses.mean()

    if orders is None:
        orders = critic_orders(step, key, *jax.tree.leaves(batch)[0].shape[:2])
    args = (params, opt_state, norm, batch, orders)
    params, opt_state, norm, losses = map_leading(train_one, args, critic_batch)
    return params, opt_state, norm, losses.mean()
