"""Epochs of shuffled minibatches, shared by the actor and critic updates."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax


def run_epochs(
    update: Callable[[Any, Any], tuple[Any, Any]],
    carry: Any,
    data: Any,
    key: jax.Array,
    epochs: int,
    num_minibatches: int,
) -> tuple[Any, Any]:
    """Apply ``update(carry, minibatch) -> (carry, metrics)`` over ``epochs`` passes.

    data: a pytree of arrays with a leading sample axis [B, ...]. Each epoch reshuffles the
    samples into ``num_minibatches`` equal minibatches. With one minibatch the order of samples
    cannot matter, so the batch is used as it is (a gather costs more than the matmuls on CPU).
    Returns the final carry and the metrics stacked [epochs, num_minibatches, ...].
    """
    batch_size = jax.tree.leaves(data)[0].shape[0]

    def one_epoch(carry, epoch_key):
        if num_minibatches == 1:
            minibatches = jax.tree.map(lambda x: x[None], data)
        else:
            order = jax.random.permutation(epoch_key, batch_size)
            minibatches = jax.tree.map(
                lambda x: x[order].reshape((num_minibatches, -1) + x.shape[1:]), data
            )
        return jax.lax.scan(update, carry, minibatches)

    return jax.lax.scan(one_epoch, carry, jax.random.split(key, epochs))
